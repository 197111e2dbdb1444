"""Every exception microservo raises on purpose.

Two families, by who has to act:

* :class:`InputError` and its children: a mistake in the user's input (a scenario key,
  a command-line option, a file). The message names the key or option, the value
  given and what is allowed. The command line prints it without a traceback and
  exits with status 2.
* :class:`SetupError`: the machine lacks something a command needs (a C compiler, an
  optional extra). Printed like an input error, exit 2.

Anything else, including these modules' other exceptions and a plain ``ValueError``,
is a bug in microservo: the command line prints its traceback.
"""
from __future__ import annotations


class MicroservoError(Exception):
    """Base of every exception microservo raises on purpose."""


class InputError(MicroservoError, ValueError):
    """The user's input is not allowed; the message names the key, the value and what is allowed."""


class ScenarioError(InputError):
    """Every problem found in one scenario (or sweep) file, one per line, each naming its key path.

    Attributes
    ----------
    problems : list of str
        One message per problem.
    source : str
        The file name, ``"defaults"`` or ``"command line"``.
    """

    def __init__(self, problems: list[str], source: str = "scenario"):
        self.problems = list(problems)
        self.source = source
        super().__init__(f"{source}: {len(problems)} problem(s):\n  " + "\n  ".join(problems))


class FMUParameterError(InputError):
    """A parameter or input the FMU rejected, or a name it does not have.

    Attributes
    ----------
    parameter : str or None
        The variable's name as in the model description (``"x.mass"``), when known.
    """

    def __init__(self, message: str, parameter: str | None = None):
        super().__init__(message)
        self.parameter = parameter


class TrackerError(InputError):
    """Features that cannot be tracked: a template with too little texture, a feature outside the frame."""


class SetupError(MicroservoError, RuntimeError):
    """The machine lacks something the command needs; the message says what to install."""


class BuildError(SetupError):
    """An FMU could not be built (no C compiler, a compile error, missing FMI headers)."""


class FMUError(MicroservoError, RuntimeError):
    """An FMI call failed for a reason other than a bad parameter."""


class AcquisitionError(MicroservoError, RuntimeError):
    """The stage did not settle at a requested position within the time allowed."""


class MicroservoWarning(UserWarning):
    """Something worth saying once that is not an error; the command line prints it as a note."""


class CacheRepairedWarning(MicroservoWarning):
    """A cached build failed its check and was rebuilt."""
