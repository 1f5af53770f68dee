"""Errors that name what was wrong and where."""


class JaxrtError(Exception):
    """Base class of every error jaxrt raises on purpose (the CLI prints these without a traceback)."""


class SceneError(JaxrtError, ValueError):
    """A scene description is invalid.

    `where` names the file (or "<python>" for the builder API) and the key path, e.g.
    ``scenes/cornell.toml: shapes[2].radius``.
    """

    def __init__(self, where: str, message: str):
        self.where = where
        self.message = message
        super().__init__(f"{where}: {message}")
