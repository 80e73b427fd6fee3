"""``python -m dbelief.belief_eval``: the command lives in :mod:`dbelief.cli.belief_eval`."""

if __name__ == "__main__":
    import sys

    from dbelief.runtime.paths import refuse_removed_options

    refuse_removed_options(sys.argv[1:])
    from dbelief.cli.belief_eval import main

    main()
