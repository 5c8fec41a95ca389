import sys

from srsa_jax.cli import main

sys.exit(main())
