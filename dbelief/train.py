"""``python -m dbelief.train``: the command lives in :mod:`dbelief.cli.train`."""

if __name__ == "__main__":
    import sys

    from dbelief.runtime.paths import refuse_removed_options

    refuse_removed_options(sys.argv[1:])
    from dbelief.runtime.paths import help_if_asked

    help_if_asked(sys.argv[1:], "config", "dbelief.cli.train")  # before the command's module imports torch
    from dbelief.cli.train import main

    main()
