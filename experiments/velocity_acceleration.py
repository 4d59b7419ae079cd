"""Paper Table I: max velocity and acceleration under bounds of 0.050 and 0.020 per step.

python experiments/velocity_acceleration.py [--quick] [--out experiments/out]
(the same as: guided-jax experiment velocity_acceleration [--quick])
"""

import sys

from guided_jax.experiments.script import main

if __name__ == "__main__":
    sys.exit(main("velocity_acceleration"))
