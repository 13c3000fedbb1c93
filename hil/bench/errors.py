"""The bench's own errors, where every part of the period can see them."""


class FcLinkError(RuntimeError):
    """The flight controller stopped answering on its link; the message names link and last frame."""
