"""The root error and the warnings of slipviz, on the ground floor: every layer imports them from here.

Every message is one line naming the file, the topic (when there is one), what
is wrong and what to do, so the CLI can print it as it is.
"""

from __future__ import annotations

import warnings
from pathlib import Path


class SlipvizError(Exception):
    """Base of every error slipviz reports to a user as one line."""


class RecordingError(SlipvizError):
    """A recording cannot be used at all (nothing usable remains)."""

    def __init__(self, path: Path | str, problem: str, fix: str, topic: str | None = None):
        self.path = Path(path)
        self.topic = topic
        self.problem = problem
        self.fix = fix
        super().__init__(format_problem(path, problem, fix, topic))


class DecodeError(SlipvizError):
    """One message cannot be decoded (wrong size, bad encoding, corrupt payload)."""


class RecordingWarning(UserWarning):
    """Part of a recording was skipped; the rest is usable."""


#: the longest line an error or warning may take on a terminal (the CLI adds "error: ")
MAX_LINE = 400


def clean(text: object, limit: int = MAX_LINE) -> str:
    """`text` as one printable line of at most `limit` characters.

    Control characters (newlines, ANSI escapes, NULs from a decode buffer) are
    shown escaped, never sent to the terminal; an over-long text keeps its start
    and its end (where the advice is) around an ellipsis.
    """
    text = str(text)
    if len(text) > 4 * limit:  # a 12 KB decode buffer: look at no more than the parts that can show
        text = text[: 2 * limit] + "\u2026" + text[-2 * limit :]
    out = []
    for ch in text:
        if ch.isprintable():
            out.append(ch)
        elif ch in "\n\r\t":
            out.append(" ")
        else:
            out.append(f"\\x{ord(ch):02x}" if ord(ch) < 256 else f"\\u{ord(ch):04x}")
    line = "".join(out)
    if len(line) > limit:
        head = max(1, limit * 3 // 5)
        tail = max(0, limit - head - 5)
        line = line[:head] + " ... " + (line[-tail:] if tail else "")
    return line


def one_line(text: object, limit: int = MAX_LINE) -> str:
    """What the CLI prints for an error or warning: clean() of the whole message."""
    return clean(text, limit)


#: the longest advice a line keeps whole: the commands it names run to ~180 characters, and cutting one in the
#: middle (`sl ... ld MODEL`) leaves nothing to copy
MAX_FIX = 240


def format_problem(path: Path | str, problem: str, fix: str, topic: str | None = None) -> str:
    fix = clean(fix, MAX_FIX)
    # the path gives way first: 80 characters of the problem and the whole advice always fit the line
    where = clean(path, max(40, min(160, MAX_LINE - 10 - 80 - len(fix))))
    where += f" [{clean(topic, 100)}]" if topic else ""
    problem = clean(problem, max(80, MAX_LINE - 10 - len(where) - len(fix)))
    return f"{where}: {problem}; {fix}"


class Terminated(KeyboardInterrupt):
    """SIGTERM (systemd, `docker stop`, a supervisor), raised where Ctrl-C would be: the same clean stop, every
    atomic write finished or removed and a live recording closed whole."""


def warn(path: Path | str, problem: str, fix: str, topic: str | None = None) -> str:
    """Emit a RecordingWarning and return its text (callers also keep it in lists)."""
    text = format_problem(path, problem, fix, topic)
    warnings.warn(text, RecordingWarning, stacklevel=2)
    return text


#: JSON headers of files slipviz reads (model files, datasets, cache entries, label stores) are small
MAX_HEADER_BYTES = 4 * 2**20
MAX_HEADER_DEPTH = 32


def parse_json_object(text: str | bytes, max_bytes: int = MAX_HEADER_BYTES, max_depth: int = MAX_HEADER_DEPTH) -> dict:
    """A file header as a dict; ValueError with a short reason for anything else.

    Bounded before parsing (size, nesting), so a hostile header costs neither
    memory nor a RecursionError; a list, a string or a number is no header.
    """
    if isinstance(text, (bytes, bytearray, memoryview)):
        if len(text) > max_bytes:
            raise ValueError(f"header of {len(text)} bytes is larger than {max_bytes}")
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError:
            raise ValueError("header is not UTF-8 text") from None
    if not isinstance(text, str):
        raise ValueError(f"header is a {type(text).__name__}, not text")
    if len(text) > max_bytes:
        raise ValueError(f"header of {len(text)} characters is larger than {max_bytes}")
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:  # nesting outside strings, before json (whose recursion a deep header overflows)
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > max_depth:
                raise ValueError(f"header nests deeper than {max_depth} levels")
        elif ch in "]}":
            depth -= 1
    import json

    try:
        value = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise ValueError(f"header is not valid JSON ({str(exc)[:80]})") from None
    if not isinstance(value, dict):
        raise ValueError(f"header is a JSON {type(value).__name__}, not an object")
    return value
