"""User-side examples: tasks brought to csa_lightning from outside the package."""
