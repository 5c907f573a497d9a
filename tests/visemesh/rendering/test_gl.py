"""rendering.gl: a missing OpenGL library is one line naming the package."""

from __future__ import annotations

import pytest

from pipeline import DeviceError
from visemesh.rendering import gl


def test_gl_failure_is_one_line_naming_the_package(monkeypatch):
    import moderngl

    def fail(**kwargs):
        raise Exception("libEGL.so.1: cannot open shared object file: No such file or directory")

    monkeypatch.setattr(moderngl, "create_context", fail)
    with pytest.raises(DeviceError) as err:
        gl.create_context()
    assert "libegl1" in str(err.value) and "\n" not in str(err.value)
    assert "libgl1-mesa-dri" in gl.describe_failure("MESA-LOADER: failed to open swrast driver")
