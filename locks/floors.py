"""Print levjax's own dependencies pinned at the lower bounds pyproject.toml claims
(``jax>=0.4.30`` -> ``jax==0.4.30``), as constraints for ``make test-oldest``: those at
their floors, everything else (the test tools, the extras) the newest that fits them."""

import re
import sys
import tomllib
from pathlib import Path

project = tomllib.loads(Path(sys.argv[1] if len(sys.argv) > 1 else "pyproject.toml").read_text())
for requirement in project["project"]["dependencies"]:
    pattern = r"\s*([A-Za-z0-9_.\-]+)\s*(?:\[[^\]]*\])?\s*.*?>=\s*([0-9][^,;\s]*)"
    floor = re.match(pattern, requirement)
    if floor is None:
        sys.exit(f"no lower bound to test in {requirement!r}")
    print(f"{floor.group(1)}=={floor.group(2)}")
