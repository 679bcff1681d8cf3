"""``python -m kls_fusion``."""
import sys

from kls_fusion.cli import main

sys.exit(main())
