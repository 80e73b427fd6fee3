"""The commands: ``python -m dbelief.<name>`` runs ``dbelief.cli.<name>.main``."""
