"""``python -m backend.gateway``: the gateway process (started by ``lbcb-om serve``)."""

from __future__ import annotations

import sys

from backend.gateway.process import main

if __name__ == "__main__":
    sys.exit(main())
