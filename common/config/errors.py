"""The one error a bad configuration raises (kept apart so that variants need not import the
settings module that applies them)."""


class ConfigError(ValueError):
    """A configuration value, file or option that cannot be used; the message says which."""
