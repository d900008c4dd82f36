"""Input text files read with a size limit, as UTF-8, every failure an error naming the file."""

from pathlib import Path


def read_text_file(path: Path, max_bytes: int, error: type[Exception]) -> str:
    """The file's text, or `error("PATH: what is wrong")`: unreadable, too large, not UTF-8."""
    try:
        with open(path, "rb") as handle:
            data = handle.read(max_bytes + 1)
    except OSError as failure:
        raise error(f"{path}: cannot read: {failure.strerror or failure}") from failure
    if len(data) > max_bytes:
        raise error(f"{path}: larger than {max_bytes} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as failure:
        line = data.count(b"\n", 0, failure.start) + 1
        raise error(f"{path}:{line}: not UTF-8 text (byte {failure.start}: "
                    f"{data[failure.start:failure.start + 1]!r})") from None
