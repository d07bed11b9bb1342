import sys

from cobrax.cli import main

sys.exit(main())
