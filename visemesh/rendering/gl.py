"""Headless OpenGL for the renderer: one EGL context per worker thread, made once and cached.

A moderngl context is bound to the thread that made it current, so every thread (a dask worker
thread, a worker process's thread) gets its own, created on first use and kept for the life of
the thread; GPU resources built for a scene are cached beside it (`cached`), so a worker that
renders many chunks of the same scene uploads its textures once. On a machine without a GPU,
Mesa's llvmpipe renders on the CPU; where a GPU is present its EGL driver is used.

When no context can be made the error is one line that names the Debian packages providing EGL
and the Mesa drivers (libegl1, libgl1, libgl1-mesa-dri).
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from pipeline import DeviceError

log = logging.getLogger(__name__)

GL_VERSION = 410  # sampler arrays indexed in loops need GLSL 4.x
CACHE_ENTRIES = 2  # scenes kept per thread; older ones release their GPU memory
INSTALL_HINT = "apt-get install -y libegl1 libgl1 libgl1-mesa-dri"

_local = threading.local()


def create_context(device_index: int = 0) -> Any:
    """A new standalone headless moderngl context (EGL, OpenGL >= 4.1 core).

    Raises DeviceError with one line naming what is missing and the package that provides it.
    """
    try:
        import moderngl
    except ImportError as exc:  # pragma: no cover - moderngl is a declared dependency
        raise DeviceError(
            f"moderngl cannot be imported ({exc}); reinstall visemesh's "
            f"dependencies (pip install -e .)"
        ) from None
    try:
        return moderngl.create_context(
            standalone=True, backend="egl", require=GL_VERSION, device_index=device_index
        )
    except Exception as exc:  # glcontext raises plain Exceptions with the loader's message
        raise DeviceError(describe_failure(str(exc))) from None


def describe_failure(message: str) -> str:
    """Turn an EGL/GL loader message into one line with the fix (the Debian package)."""
    text = " ".join(message.split()) or "unknown error"
    low = text.lower()
    if "libegl" in low or "egl.so" in low:
        return (
            f"no EGL library for headless OpenGL ({text}); install it: {INSTALL_HINT} "
            f"(package libegl1)"
        )
    if "libgl" in low or "dri" in low or "swrast" in low or "driver" in low:
        return (
            f"no OpenGL driver for EGL ({text}); install Mesa's drivers: {INSTALL_HINT} "
            f"(package libgl1-mesa-dri)"
        )
    if "version" in low or "require" in low:
        return (
            f"the OpenGL driver is older than {GL_VERSION // 100}.{GL_VERSION % 100 // 10} "
            f"({text}); install a current Mesa: {INSTALL_HINT}"
        )
    return (
        f"cannot create a headless OpenGL context with EGL ({text}); install EGL and "
        f"Mesa's drivers: {INSTALL_HINT}"
    )


def context() -> Any:
    """This thread's moderngl context, created on first use."""
    ctx = getattr(_local, "ctx", None)
    if ctx is None:
        ctx = create_context()
        _local.ctx = ctx
        _local.cache = OrderedDict()
        log.debug("GL context: %s, OpenGL %s", ctx.info.get("GL_RENDERER"), ctx.version_code)
    return ctx


def cached(key: str, build: Callable[[Any], Any]) -> Any:
    """``build(ctx)`` once per thread and key; the result is kept for the next chunk.

    The least recently used entry beyond `CACHE_ENTRIES` is dropped, calling its ``release()``
    if it has one, so a long-lived worker does not keep every scene's textures.
    """
    ctx = context()
    cache: OrderedDict = _local.cache
    if key in cache:
        cache.move_to_end(key)
        return cache[key]
    value = build(ctx)
    cache[key] = value
    while len(cache) > CACHE_ENTRIES:
        _, old = cache.popitem(last=False)
        release = getattr(old, "release", None)
        if release is not None:
            release()
    return value


def renderer_name() -> str:
    """The GL renderer string of this thread's context ("llvmpipe (LLVM 15...)")."""
    return str(context().info.get("GL_RENDERER", "unknown"))
