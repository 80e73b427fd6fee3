"""``python -m dbelief.soak``: the command lives in :mod:`dbelief.cli.soak`."""

if __name__ == "__main__":
    import sys

    from dbelief.runtime.paths import refuse_removed_options

    refuse_removed_options(sys.argv[1:])
    from dbelief.cli.soak import main

    main()
