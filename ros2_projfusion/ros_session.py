"""One ``rclpy`` session for a process's ``main()``: init on entry, shutdown on exit."""
from __future__ import annotations

import contextlib
from typing import Iterator

__all__ = ["ros_session"]


@contextlib.contextmanager
def ros_session(argv: list[str] | None) -> Iterator[None]:
    """``with rclpy.init(args=argv):`` where rclpy returns a context manager, else init + shutdown.

    Jazzy's rclpy 7.1 returns None from ``init``; later releases return a context manager.
    """
    import rclpy  # noqa: PLC0415 - here, so that importing this module needs no ROS

    ctx = rclpy.init(args=argv)
    if hasattr(ctx, "__enter__"):
        with ctx:
            yield
        return
    try:
        yield
    finally:
        rclpy.try_shutdown()
