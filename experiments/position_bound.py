"""Paper Fig. 5: posterior and prior samples adapted to a cuboid.

python experiments/position_bound.py [--quick] [--out experiments/out]
(the same as: guided-jax experiment position_bound [--quick])
"""

import sys

from guided_jax.experiments.script import main

if __name__ == "__main__":
    sys.exit(main("position_bound"))
