# Move Hanoi Rings (TACO paper, Appendix A): a real-robot recipe with the paper's parameters
# (T = 49, K1 = 32, K2 = 8). Point data.path at your LeRobot v3.0 dataset of demos and rollouts
# (relative to this file), with keyframes in its episodes sidecar or a keyframe file.
name: move_hanoi_rings
description: Move Hanoi Rings
instruction: move the top ring to the left peg and the next ring to the right peg
subtasks:
  - grasp the top ring
  - place the top ring on the left peg
  - grasp the second ring
  - place the second ring on the right peg
iterations: 3
data:
  path: data/move_hanoi_rings
anchor: {window: 10, eps: 0.01, max_anchors: 10}
imagine: {k1: 32, horizon: 48, seed: 0}
calibrate: {sources: [demo], quantile: 0.001, margin: 0.25}
filter: {k2: 8, tau_p: 0.05, workspace: [0.2, 0.8, -0.45, 0.45, 0.0, 0.6]}
label: {ratio: "1:1"}
backends:
  value: {type: idvm, train: {epochs: 20, batch_size: 64, image_size: 224, backbone: cnn}}
  generator: {type: vtdit, train: {}}
