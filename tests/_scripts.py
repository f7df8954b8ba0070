"""Load a script of the repository (an example, a results tool) as a module, for the tests
of its pieces."""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def load_script(relpath: str):
    """The script at ``ROOT / relpath`` as a module, registered in ``sys.modules`` under
    its file's stem (dataclasses and minari look a module up by its name)."""
    path = ROOT / relpath
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = module
    spec.loader.exec_module(module)
    return module
