"""Paper Fig. 4: multi-robot against single-robot training, tested on the unseen Panda.

python experiments/multi_robot.py [--quick] [--out experiments/out]
(the same as: guided-jax experiment multi_robot [--quick])
"""

import sys

from guided_jax.experiments.script import main

if __name__ == "__main__":
    sys.exit(main("multi_robot"))
