"""The one exception type for errors a user can cause."""


class ClarifyError(Exception):
    """A user-caused error (bad input, bad file, bad config).

    The CLI prints ``str(error)`` on one line and exits with status 2.
    """


def one_line(text: object, limit: int | None = 300) -> str:
    """``text`` with every run of whitespace (newlines too) as one space, cut to ``limit`` characters (None: uncut)."""
    text = " ".join(str(text).split())
    return text if limit is None or len(text) <= limit else text[: limit - 3] + "..."
