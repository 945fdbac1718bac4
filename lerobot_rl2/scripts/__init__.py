"""The ``rl2-*`` console scripts. Importing this package installs the plugin's LeRobot patches (the dataset query,
the Meta-World fix: :mod:`lerobot_rl2.patches`) in the script's process: these commands ask for them."""

from lerobot_rl2 import patches as _patches

_patches.install(*_patches.PATCHES)
