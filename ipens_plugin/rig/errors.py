"""The one error type of the rig: bad input or a failed reconstruction, reported as one line (exit 2)."""


class RigError(RuntimeError):
    """Input the rig cannot turn into a dataset; the message is meant for the user as is."""
