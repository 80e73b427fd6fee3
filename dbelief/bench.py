"""``python -m dbelief.bench``: the command lives in :mod:`dbelief.cli.bench`."""

if __name__ == "__main__":
    import sys

    from dbelief.runtime.paths import refuse_removed_options

    refuse_removed_options(sys.argv[1:])
    from dbelief.runtime.paths import help_if_asked

    help_if_asked(sys.argv[1:], "bench", "dbelief.cli.bench")  # before the command's module imports torch
    from dbelief.cli.bench import main

    main()
