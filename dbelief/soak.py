"""``python -m dbelief.soak``: the command lives in :mod:`dbelief.cli.soak`."""

if __name__ == "__main__":
    from dbelief.cli.soak import main

    main()
