"""One base class for bad input: every error the package raises about its input is an InputError (the CLI's one
line, exit status 2); a plain ValueError is a bug (tests/test_cli.py checks that it shows its traceback)."""

import pytest

from crop_verify.backend import BackendError
from crop_verify.errors import InputError
from crop_verify.experiment import ConfigError
from crop_verify.io import InUseError
from crop_verify.onnx_io import OnnxError
from crop_verify.properties import PropertyError
from crop_verify.report import ReportError
from crop_verify.results import ResultsError
from crop_verify.rl.checkpoint import RunError
from crop_verify.rl.config import ConfigError as TrainConfigError
from crop_verify.shipped import property_set_path, resolve_properties
from crop_verify.verify import VerifyOptions
from crop_verify.vnncomp import InstanceError
from crop_verify.vnnlib import VnnlibError


@pytest.mark.parametrize("error", [BackendError, ConfigError, InUseError, OnnxError, PropertyError, ReportError,
                                   ResultsError, RunError, TrainConfigError, InstanceError, VnnlibError])
def test_every_bad_input_error_is_an_input_error(error):
    assert issubclass(error, InputError) and issubclass(InputError, ValueError)


def test_bad_input_reaching_the_cli_raises_input_errors():
    with pytest.raises(InputError, match="max_boxes"):
        VerifyOptions(batch_size=64, max_boxes=8)
    with pytest.raises(InputError, match="not a shipped property set"):
        property_set_path("nonesuch")
    with pytest.raises(InputError, match="nonesuch: no such file"):
        resolve_properties("nonesuch")
