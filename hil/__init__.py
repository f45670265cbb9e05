"""``hil``: a hardware-in-the-loop bench for a road spreader's spreading-width actuator."""


def __getattr__(name: str) -> str:
    # Looked up on first use: ``python -m hil`` imports this package before its ``__main__``
    # takes over Ctrl-C, so it imports nothing (importlib.metadata takes a few ms).
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            return version("hil")
        except PackageNotFoundError:  # a checkout that is not installed
            return "0+unknown"
    raise AttributeError(f"module 'hil' has no attribute {name!r}")
