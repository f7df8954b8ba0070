"""The ``levjax`` command: ``demo``, ``reproduce``, ``evaluate`` and ``leverages``.

* ``levjax demo`` / ``levjax reproduce``: the paper's pipeline (:mod:`levjax.experiment`);
* ``levjax evaluate POLICY_FILE``: score a saved policy (:mod:`levjax.policies`) on a
  track; with the pipeline's ``--seed``, ``--cars`` and ``--runs`` the numbers are the
  pipeline's own;
* ``levjax leverages DATA --out FILE``: per-demonstrator leverages of your own
  demonstrations (:func:`levjax.recipes.estimate_leverages`).

The benchmarks are scripts in the source checkout (``benchmarks/``, ``make bench``), not
part of the installed package, so they have no subcommand.

Run ``levjax <command> --help`` for the options. Errors a user can cause (an output
directory that cannot be written, an unknown scale, a damaged cache file, a size option
out of its range) print one line on stderr and exit with status 2, having written
nothing. No command writes onto one of its inputs or replaces a file the user did not
name (:mod:`levjax.cli._paths` states the rules), and every output path is checked
before any computation.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path

from levjax.cli import _commands
from levjax.cli._parser import build_parser

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    # XLA's C++ log lines are not the user's business: a warm compilation cache logs a
    # warning for every program it reads back ("Assume version compatibility"), and on
    # AVX-512 machines an error too ("Target machine feature +prefer-no-gather is not
    # supported ... could lead to SIGILL": jaxlib compares LLVM's tuning preferences
    # with the host's instruction sets, jax-ml/jax#38445; the program loads and runs).
    # The cache keeps one folder per processor (_processor_tag), so that a program never
    # meets a processor it was not compiled for. A failure that matters reaches Python as
    # an exception. Set before jaxlib loads; a user's own TF_CPP_MIN_LOG_LEVEL wins
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    parser = build_parser()
    args = parser.parse_args(argv)
    if not 0 <= args.blas_threads <= 4096:
        parser.error(f"--blas-threads must be >= 0 and at most 4096, got {args.blas_threads}")
    from levjax import linalg

    _use_compile_cache(_compile_cache_dir(args.compile_cache))
    with linalg.blas_threads(args.blas_threads or None):
        return _command(args)


def _compile_cache_dir(option: str | None) -> Path | None:
    """The compilation cache folder ``--compile-cache`` names (``None``: off)."""
    value = option if option is not None else os.environ.get("LEVJAX_COMPILE_CACHE")
    if value is not None:
        return None if value.strip().lower() in ("", "none", "off") else Path(value)
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg:
        return Path(xdg) / "levjax" / "xla"
    try:
        return Path.home() / ".cache" / "levjax" / "xla"
    except RuntimeError:  # no home folder to find: no cache
        return None


def _processor_tag(cpuinfo: str | None = None) -> str:
    """This machine's processor as a folder name: its architecture and a digest of its
    model and instruction-set flags (the first ``model name``/``flags`` lines of
    ``/proc/cpuinfo``, or ARM's ``CPU part``/``Features``; ``cpuinfo`` replaces the file).

    XLA compiles CPU programs for the processor it runs on, and JAX's cache key does not
    say which: a cache in a home folder that several machines share would hand a program
    with AVX-512 instructions to a processor without them (SIGILL). One folder per tag
    keeps them apart.

    >>> _processor_tag("model name : A\\nflags : sse avx2\\n").split("-")[1]
    'e8cc85759711'
    """
    import hashlib
    import platform

    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text(errors="replace")
        except OSError:  # not Linux: the processor's name is what Python knows
            cpuinfo = platform.processor()
    seen: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key in ("model name", "flags", "CPU part", "Features") and key not in seen:
            seen[key] = " ".join(value.split())
    text = "\n".join(f"{k}={seen[k]}" for k in sorted(seen)) or cpuinfo
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    return f"{platform.machine() or 'cpu'}-{digest}"


def _use_compile_cache(path: Path | None) -> None:
    """Point JAX's persistent compilation cache at ``path``'s folder for this processor
    (:func:`_processor_tag`) for this process (a process setting, like x64, so only the
    command sets it). A folder that cannot be created or written only costs the speed-up:
    one line on stderr, and the run goes on."""
    if path is None:
        return
    from levjax.experiment.cache import check_output_dir

    path = path / _processor_tag()
    try:
        check_output_dir(path, what="compile cache", marker=False)
    except OSError as err:
        print(f"levjax: {err}; running without it", file=sys.stderr)
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    # every program: most of a run's ~220 compilations take 0.1-4 s, and reading one back
    # costs milliseconds (the demo's cache is ~5 MB). The folder is never pruned (a new
    # jax version writes new entries beside the old ones): delete it at any time.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _command(args) -> int:
    if args.command == "demo":
        return _commands.run_pipeline("demo", args)
    if args.command == "evaluate":
        return _commands.evaluate(args)
    if args.command == "leverages":
        return _commands.leverages(args)
    if args.command == "train":
        return _commands.train(args)
    if args.command in ("sweep", "curve"):
        return _commands.study(args)
    return _commands.run_pipeline(args.scale, args)


if __name__ == "__main__":
    sys.exit(main())
