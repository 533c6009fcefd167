"""The package's lazily imported names (PEP 562): each one resolves, and the README's calls are there."""

import circlepose


def test_every_exported_name_and_module_resolves():
    for name in circlepose.__all__ + sorted(circlepose._MODULES):
        assert getattr(circlepose, name) is not None, name
    assert callable(circlepose.calibrate_images) and callable(circlepose.load_target)
    # (`locate` was its module's name, so `from circlepose import locate` gave the module, not the function.)
    assert circlepose.locate is circlepose.location.locate


def test_locate_is_the_function_after_its_module_is_imported():
    import circlepose.location  # noqa: F401  (an attribute named for a submodule became the module)
    from circlepose import locate

    assert locate is circlepose.location.locate
