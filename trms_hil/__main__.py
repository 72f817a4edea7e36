import sys

from trms_hil.cli import main

sys.exit(main())
