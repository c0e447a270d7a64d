"""The one exception type the command line turns into a one-line error."""


class WarpradError(Exception):
    """Bad input or a result that cannot be trusted.

    ``path`` names the file at fault (input stage or output target) so the
    command line can print ``warprad: error: PATH: MESSAGE`` and exit non-zero.
    """

    def __init__(self, path, message: str):
        super().__init__(message)
        self.path = str(path) if path is not None else None
        self.message = message

    def __str__(self) -> str:
        return f"{self.path}: {self.message}" if self.path else self.message
