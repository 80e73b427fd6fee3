"""``python -m dbelief.bench``: the command lives in :mod:`dbelief.cli.bench`."""

if __name__ == "__main__":
    from dbelief.cli.bench import main

    main()
