import sys

from tadpole.cli import main

sys.exit(main())
