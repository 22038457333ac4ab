"""Input errors the command line turns into one line on stderr and exit code 2."""


class InputError(ValueError):
    """Bad user input; the message is one line that names the file (and place) at fault."""


class ShapeError(InputError):
    """A shape or structure file that cannot be used."""


class PlanFormatError(InputError):
    """A plan file that is not of the `modquad-plan/1` form."""


class PlanningError(RuntimeError):
    """The planner found no plan satisfying the rules (a bug or an impossible request)."""
