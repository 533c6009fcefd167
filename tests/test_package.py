"""The package's lazily imported names (PEP 562): each one resolves, and the README's calls are there."""

import circlepose


def test_every_exported_name_and_module_resolves():
    for name in circlepose.__all__ + sorted(circlepose._MODULES):
        assert getattr(circlepose, name) is not None, name
    assert callable(circlepose.calibrate_images) and callable(circlepose.load_target)
    assert callable(circlepose.locate.locate)  # (the module: `locate` is its function)
