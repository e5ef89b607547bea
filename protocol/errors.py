"""Errors shared by every side of cablebot."""


class InputError(ValueError):
    """Bad input from a user: an unreadable or invalid file, an unknown key, an infeasible pose.

    Command-line front ends turn it into a one-line message on stderr and exit code 2.
    The message must name what is wrong (the key, the file, the waypoint).
    """


class ConfigurationError(RuntimeError):
    """The bus's configuration phase refused to move the robot: a drive did not boot, refused an SDO
    or a PDO mapping, or is not in the mode the cycle needs (the message names the drive / node and
    the object).

    Like a failed preflight (``cablebot check``), this is not a failure of the program but a
    deployment that is not safe to run: command-line front ends say so in one line and exit 3.
    """
