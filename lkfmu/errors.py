"""The exceptions lkfmu raises; each names what was wrong."""


class LkfmuError(Exception):
    """Base class of every error raised by lkfmu."""


class ModelDomainError(LkfmuError, ValueError):
    """A state or input lies outside the vehicle model's domain (Assumption 4, eq. 13)."""


class RoadError(LkfmuError, ValueError):
    """A road, track or obstacle definition is invalid (e.g. eq. 15 violated)."""


class ScenarioError(LkfmuError, ValueError):
    """A scenario file is invalid; the message names the file, the field and the allowed range."""


class MissingModuleError(LkfmuError, ImportError):
    """An optional module a feature needs is not installed in the running Python."""


def import_needed(module: str, needed_for: str):
    """Import `module`, or raise MissingModuleError naming it and the feature that needs it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as error:
        top = module.split(".")[0]
        raise MissingModuleError(f"{top} is not installed in this Python: {needed_for} needs it "
                                 f"(pip install {top})") from error


def clip(message: str, limit: int = 160) -> str:
    """A message cut to about `limit` characters, keeping its start: a list in it (items joined
    by ", ") loses its last items to a "..." and keeps its closing bracket."""
    if len(message) <= limit:
        return message
    cut = message.rfind(", ", 0, limit)
    head = message[:cut] if cut > 0 else message[:limit]
    closing = {"(": ")", "[": "]", "{": "}"}
    opened = []
    for char in head:
        if char in closing:
            opened.append(closing[char])
        elif opened and char == opened[-1]:
            opened.pop()
    return head + (", ..." if cut > 0 else "...") + "".join(reversed(opened))
