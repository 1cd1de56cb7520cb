"""The one base class of the package's bad-input errors."""


class InputError(ValueError):
    """Input the package refuses (a file, an option value, a model, a run or runs dir), with one line saying why.

    Every error of the package about its input derives from it (``PropertyError``, ``OnnxError``, ``ResultsError``,
    ``VnnlibError``, ``InstanceError``, the ``ConfigError`` classes, ...). The CLI reports an ``InputError`` as one
    line on stderr with exit status 2; any other exception is a bug and shows its traceback. It is a ``ValueError``
    so that callers catching ``ValueError`` keep working.
    """


class ConfigError(InputError):
    """A configuration (a trainer hyper-parameter, an experiment config, an env id) is out of range or malformed; the
    message names the field."""
