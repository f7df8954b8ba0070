"""``python -m levjax.cli``: the ``levjax`` command."""

import sys

from levjax.cli import main

__all__: list[str] = []

if __name__ == "__main__":
    sys.exit(main())
