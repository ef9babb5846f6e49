"""The project's one error type for bad input and impossible parameters."""


class LimlocError(ValueError):
    """Invalid input or parameters. The message is one line naming what is wrong.

    The CLI prints it as ``error: <message>`` and exits with code 2.
    """

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))
