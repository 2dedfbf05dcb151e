"""The built-in appearance backends, one module each, registered by :mod:`flose.features.appearance.registry`."""
