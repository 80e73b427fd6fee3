"""``python -m dbelief.belief_eval``: the command lives in :mod:`dbelief.cli.belief_eval`."""

if __name__ == "__main__":
    from dbelief.cli.belief_eval import main

    main()
