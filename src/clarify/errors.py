"""The one exception type for errors a user can cause."""


class ClarifyError(Exception):
    """A user-caused error (bad input, bad file, bad config).

    The CLI prints ``str(error)`` on one line and exits with status 2.
    """
