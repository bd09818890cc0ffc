"""Errors whose messages tell the user what to change. The CLI prints them without a traceback."""


class AgenticVLAError(Exception):
    """Base class of every user-facing error raised by agentic_vla."""


class UnknownTaskError(AgenticVLAError, KeyError):
    def __str__(self) -> str:  # KeyError would otherwise quote the whole message
        return str(self.args[0]) if self.args else ""


class InvalidInstructionError(AgenticVLAError, ValueError):
    pass


class ConfigError(AgenticVLAError, ValueError):
    pass
