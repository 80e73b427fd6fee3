"""``python -m dbelief.train``: the command lives in :mod:`dbelief.cli.train`."""

if __name__ == "__main__":
    from dbelief.cli.train import main

    main()
