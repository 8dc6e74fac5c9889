"""Keeping the tests' stand-ins honest: a fake's methods must take exactly the real methods' parameters."""

import inspect


def assert_same_parameters(fake: type, real: type, *methods: str) -> None:
    """Each of ``methods`` has the same parameter names, kinds and defaults on ``fake`` as on ``real``."""
    for name in methods:
        expected = [(p.name, p.kind, p.default) for p in inspect.signature(getattr(real, name)).parameters.values()]
        actual = [(p.name, p.kind, p.default) for p in inspect.signature(getattr(fake, name)).parameters.values()]
        assert actual == expected, f"{fake.__name__}.{name} drifted from {real.__name__}.{name}"
