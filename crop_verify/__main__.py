"""``python -m crop_verify``: the ``crop-verify`` command."""

from crop_verify.cli import main

main()
