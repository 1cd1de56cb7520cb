"""``python -m crop_verify.experiment STEP RUN_DIR EXPERIMENT_JSON``: one post-training step of a run
(the runner's ``POST_COMMAND``; see ``crop_verify.experiment.steps``)."""

import sys

from crop_verify.experiment.steps import main

sys.exit(main(sys.argv[1:]))
