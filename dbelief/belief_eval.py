"""``python -m dbelief.belief_eval``: the command lives in :mod:`dbelief.cli.belief_eval`."""

if __name__ == "__main__":
    import sys

    from dbelief.runtime.paths import refuse_removed_options

    refuse_removed_options(sys.argv[1:])
    from dbelief.runtime.paths import help_if_asked

    help_if_asked(sys.argv[1:], "belief_eval", "dbelief.cli.belief_eval")  # before the command's module imports torch
    from dbelief.cli.belief_eval import main

    main()
