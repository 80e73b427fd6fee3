"""``python -m dbelief.evaluate``: the command lives in :mod:`dbelief.cli.evaluate`."""

if __name__ == "__main__":
    import sys

    from dbelief.cli.evaluate import main

    sys.exit(main())
