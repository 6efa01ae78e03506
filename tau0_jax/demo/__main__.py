"""`python -m tau0_jax.demo`: see tau0_jax.demo."""

import sys

from tau0_jax.demo.cli import main

sys.exit(main())
