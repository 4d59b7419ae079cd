"""Paper Fig. 7: beam search around spheres; success rate and goal error.

python experiments/obstacles.py [--quick] [--out experiments/out]
(the same as: guided-jax experiment obstacles [--quick])
"""

import sys

from guided_jax.experiments.script import main

if __name__ == "__main__":
    sys.exit(main("obstacles"))
