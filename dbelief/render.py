"""``python -m dbelief.render``: the command lives in :mod:`dbelief.cli.render`."""

if __name__ == "__main__":
    from dbelief.cli.render import main

    main()
