import sys

from torchtrack.commands.cli import main

sys.exit(main())
