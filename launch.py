#!/usr/bin/env python
"""The one entry point of glucorl: `python launch.py --help`."""

import sys

from glucorl.cli import main

if __name__ == "__main__":
    sys.exit(main())
