"""``python -m pcstream``: the ``pcstream`` command."""
import sys

from pcstream.cli import main

if __name__ == "__main__":
    sys.exit(main())
