"""The ``kltnet`` subcommands: each module parses its frozen dataclass of options (tyro), calls
library functions and prints or writes what they return.  ``kltnet_jax.cli`` dispatches to them.
Nothing in the library imports this package."""
