"""Checks of the command line's options that several commands share, run before any work.

A value that cannot serve ends in a ``ValueError`` naming the option and what was expected, which
``python -m tcref`` prints as one line (exit status 2).
"""


def check_counts(*checks):
    """Check ``(option, value, least)`` triples: each ``value`` (``None``: left out) a count >= ``least``.

    Raises:
        ValueError: for the first that is not, e.g. ``--threads: expected a count >= 1, got 0``.
    """
    for option, value, least in checks:
        if value is not None and value < least:
            raise ValueError(f"{option}: expected a count >= {least}, got {value}")
