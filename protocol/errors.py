"""Errors shared by every side of cablebot."""


class InputError(ValueError):
    """Bad input from a user: an unreadable or invalid file, an unknown key, an infeasible pose.

    Command-line front ends turn it into a one-line message on stderr and exit code 2.
    The message must name what is wrong (the key, the file, the waypoint).
    """
