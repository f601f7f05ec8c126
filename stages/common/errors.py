"""The one exception a stage raises for input it cannot use."""

__all__ = ["BadInput"]


class BadInput(ValueError):
    """An entry (a mesh, a frame, a grasp file) that a stage cannot use.

    The runner turns it into a quarantine row ``(entry, stage, reason)`` and the run goes on.
    The message is the reason a user reads, so it says what is wrong and, where it can, what to
    do about it (for example "no faces: the file holds points only").
    """
