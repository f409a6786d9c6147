import sys

from .entry import run


def main() -> int:
    """The ``nm_core`` command."""
    return run("nm_core", "nm_core.cli")


if __name__ == "__main__":
    sys.exit(main())
