"""The one error type of the asset pipeline: a one-line message that names the file and the problem."""


class AssetError(ValueError):
    """A bad input or a failed geometric step; ``str(err)`` is a single line for the CLI."""

    def __init__(self, message: str, path=None):
        message = " ".join(str(message).split())  # always one line
        super().__init__(f"{path}: {message}" if path is not None else message)
        self.path = path
