"""The Hydra config, shipped as the package ``dbelief.conf`` (see ``dbelief.runtime.paths``).

A regular package rather than a namespace one: setuptools' editable finder maps a namespace
package only at the top level, so ``dbelief.conf`` without this file imports from a wheel but
not from an editable install.
"""
