"""Case studies built on the bayesmpc core: each one a package that knows its own plant."""
