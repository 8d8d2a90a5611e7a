"""The one exception type for mistakes a user can make (bad path, bad bag, bad checkpoint, bad value).

`doe-ros` prints its message as one line and exits 1, without a traceback. Code in every layer raises it
(or ValueError for programming-level misuse of an API); nothing else catches it.
"""


class UserError(Exception):
    """A problem the user can fix; the message names the thing and what was expected."""
