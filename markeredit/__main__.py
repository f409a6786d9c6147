import sys

from nm_core.entry import run


def main() -> int:
    """The ``markeredit`` command."""
    return run("markeredit", "markeredit.cli")


if __name__ == "__main__":
    sys.exit(main())
