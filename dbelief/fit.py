"""``python -m dbelief.fit``: the command lives in :mod:`dbelief.cli.fit`."""

if __name__ == "__main__":
    import sys

    from dbelief.runtime.paths import refuse_removed_options

    refuse_removed_options(sys.argv[1:])
    from dbelief.runtime.paths import help_if_asked

    help_if_asked(sys.argv[1:], "fit", "dbelief.cli.fit")  # before the command's module imports torch
    from dbelief.cli.fit import main

    main()
