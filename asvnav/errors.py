"""Exceptions shared across asvnav, and the escaping of untrusted text in their messages."""

#: The longest error message the CLI prints (characters; longer ones are cut with "...").
MAX_ERROR_CHARS = 2000
#: The most lines the CLI prints of a message that is several lines by design.
MAX_ERROR_LINES = 40


class UserError(Exception):
    """An error caused by the user's input; the CLI prints it as one line, no traceback, and
    exits with `exit_code`."""

    exit_code: int = 2
    #: True if the message is several lines by design (a child process's log tail): the CLI
    #: keeps its line breaks, and escapes each line.
    multiline: bool = False


def printable(text: object, limit: int = 200) -> str:
    """`text` made safe to print: non-printable characters (terminal escapes, newlines, NUL,
    lone surrogates) escaped as ``\\xNN``/``\\uNNNN``, cut to `limit` characters (with "...")."""
    s = text if isinstance(text, str) else str(text)
    if len(s) > 4 * limit:
        s = s[: 4 * limit]
    if not s.isprintable():  # a backslash doubled too, so that "\\n" cannot pass for "\n"
        s = "".join(ch if ch.isprintable() and ch != "\\" else ascii(ch)[1:-1] for ch in s)
    return s if len(s) <= limit else s[: max(0, limit - 3)] + "..."


def error_text(exc: BaseException) -> str:
    """The message of `exc` as the CLI prints it: one printable line of at most
    MAX_ERROR_CHARS (a message may quote a hostile file or peer), or, for a UserError that is
    `multiline`, at most MAX_ERROR_LINES such lines (the last saying how many were left
    out)."""
    text = str(exc)
    if isinstance(exc, UserError) and exc.multiline:
        lines = text.split("\n")
        if len(lines) > MAX_ERROR_LINES:
            left = len(lines) - (MAX_ERROR_LINES - 1)
            lines = [*lines[: MAX_ERROR_LINES - 1], f"... ({left} more line(s))"]
        shown = [printable(line, MAX_ERROR_CHARS) for line in lines]
        return "\n".join(shown)
    return printable(text, MAX_ERROR_CHARS)
