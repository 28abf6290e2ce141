"""errors.describe: any exception as the one line the logs and replies show."""

from __future__ import annotations

from machdr.shared.errors import CaptureFileError, ConfigError, MachdrError, describe


def test_a_machdr_error_is_its_message_and_hint():
    assert describe(ConfigError("bad key", hint="fix it")) == "bad key (hint: fix it)"
    assert describe(CaptureFileError("x.mcap: truncated")) == \
        f"x.mcap: truncated (hint: {CaptureFileError.hint})"
    assert describe(MachdrError("no hint")) == "no hint"


def test_anything_else_is_its_type_and_message_on_one_line():
    assert describe(OSError(28, "No space left on device")) == \
        "OSError: [Errno 28] No space left on device"
    assert describe(KeyError("gains")) == "KeyError: 'gains'"
    assert describe(ValueError("two\n  lines")) == "ValueError: two lines"
    assert describe(TimeoutError()) == "TimeoutError"
