"""Errors the core raises on bad input, with a message meant for the user."""


class ConfigError(ValueError):
    """A configuration the method cannot run with (too few cameras, singular test moves, ...)."""


class ObservationError(ValueError):
    """An observation that is not a finite image position."""
