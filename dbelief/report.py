"""``python -m dbelief.report``: the command lives in :mod:`dbelief.cli.report`."""

if __name__ == "__main__":
    from dbelief.cli.report import main

    main()
