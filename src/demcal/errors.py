"""User-facing errors: the CLI prints them in one line and exits with code 2."""


class DemcalError(Exception):
    """A problem with the user's input (study file, data table, arguments) or environment.

    The message must name what is wrong and where (key, file, column) so that the user can fix it
    without a traceback.
    """

    exit_code = 2
