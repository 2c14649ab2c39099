"""The error every entry point reports as one line (exit code 2) with nothing written."""


class UsageError(Exception):
  """Bad input from the user (a flag, a setting, a run directory): the message names it."""
