"""The one exception type the perception library raises for bad input; its message is a single line for the user."""


class AnyOKPError(ValueError):
    """Bad input or a mismatched file: the message names the problem and what to do."""
