"""``python -m dbelief.fit``: the command lives in :mod:`dbelief.cli.fit`."""

if __name__ == "__main__":
    from dbelief.cli.fit import main

    main()
