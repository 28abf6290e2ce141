"""The agent's local control socket: requests reach the daemon's handlers; bad input is refused."""

import asyncio
import threading

import pytest

from machdr.agent import control
from machdr.shared.errors import ConfigError


def serve(tmp_path, handlers):
    """Run a ControlServer on its own loop in a thread; returns (stop, thread)."""
    ready = threading.Event()
    box = {}

    def main():
        async def go():
            srv = control.ControlServer(control.socket_path(tmp_path), handlers)
            await srv.start(None)
            box["stop"] = asyncio.Event()
            box["loop"] = asyncio.get_running_loop()
            ready.set()
            await box["stop"].wait()
            await srv.close()
        asyncio.run(go())

    t = threading.Thread(target=main, daemon=True)
    t.start()
    assert ready.wait(5)
    return lambda: box["loop"].call_soon_threadsafe(box["stop"].set), t


def test_request_reply_and_errors(tmp_path):
    async def echo(req):
        return {"echo": req["x"]}

    async def bad(req):
        raise ConfigError("no such axis 'W'", hint="use X")

    stop, t = serve(tmp_path, {"echo": echo, "bad": bad})
    try:
        assert control.daemon_running(tmp_path)
        assert control.request(tmp_path, "echo", x=3) == {"echo": 3}
        with pytest.raises(control.ControlError, match="no such axis"):
            control.request(tmp_path, "bad")
        with pytest.raises(control.ControlError, match="unknown op"):
            control.request(tmp_path, "format_disk")
        # A second server on the same state directory is refused while the first is alive.
        with pytest.raises(control.ControlError, match="already running"):
            asyncio.run(control.ControlServer(control.socket_path(tmp_path), {}).start(None))
    finally:
        stop()
        t.join(5)
    assert not control.daemon_running(tmp_path)
    with pytest.raises(control.ControlError, match="cannot reach"):
        control.request(tmp_path, "echo", x=1)
