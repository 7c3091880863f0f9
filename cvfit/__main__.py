"""``python -m cvfit`` and the ``cvfit`` console script: SIGINT and SIGTERM are handled from the
first line, so that one that comes while the command's modules load is one line and exit 130 or 143 too."""

from . import _signals


def main() -> None:
    _signals.install()
    from .cli import entry

    entry()


if __name__ == "__main__":
    main()
