"""Paper Fig. 6: Brownian-bridge via points with and without CBS, against ProMP.

python experiments/via_points.py [--quick] [--out experiments/out]
(the same as: guided-jax experiment via_points [--quick])
"""

import sys

from guided_jax.experiments.script import main

if __name__ == "__main__":
    sys.exit(main("via_points"))
