# The demo mixture: the three synthetic regimes `make demo` writes under demo_out/sets/.
#
# Relative paths resolve against `root`, which is itself relative to this file's folder: `..` is the repository
# root, so this file works from any working directory. (Without `root`, paths are relative to this file's folder.)
root: ..
seed: 0
epoch_samples: 3000        # global samples per epoch; quotas by largest remainder: 750 / 1500 / 750
sources:
  - {name: tabletop, path: demo_out/sets/tabletop, weight: 1.0}
  - {name: rooms,    path: demo_out/sets/rooms,    weight: 2.0}
  - {name: outdoor,  path: demo_out/sets/outdoor,  weight: 1.0}
