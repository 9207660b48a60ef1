"""The lab: apparatus the tests, the benchmarks and the tools share, and none of the product.

Synthesized speech (`speechgen`), franky-sim processes (`franka_sim`), a raw publisher of
arbitrary bytes on a cell's keys (`raw_publisher`), the chaos harness (`chaos`) and claimed
loopback ports (`loopback`). It may import the product (runtime, agents, hmi); only tests,
benchmarks and tools import it (.importlinter), and it imports none of them. Test-only
helpers (pytest waits, the in-memory bus) stay in tests/support.
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# The CLI in a child process, independent of where the console script was installed.
SHOPFLOOR = [sys.executable, "-c", "import sys; from runtime.cli import main; sys.exit(main())"]
