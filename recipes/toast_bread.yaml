# Toast Bread (TACO paper, Appendix A): a real-robot recipe with the paper's parameters
# (T = 49, K1 = 32, K2 = 8, two iterations as in the paper). data.path is your annotated set: a LeRobot
# v3.0 dataset of demos (and annotated successes and failures, if you have them)
# (relative to this file), with keyframes in its episodes sidecar or a keyframe file. data.rollouts
# lists each iteration's policy rollouts, which need only their outcome (sidecar or outcomes JSON);
# add the next one when you have collected it and rerun: `tacodata run` resumes.
name: toast_bread
description: Toast Bread
instruction: put two slices of bread into the toaster
subtasks:
  - grasp the first slice
  - insert the first slice into the toaster
  - grasp the second slice
  - insert the second slice
iterations: 2
data:
  path: data/toast_bread
  rollouts:
    - data/toast_bread-rollouts-1
    - {path: data/toast_bread-rollouts-2, outcomes: data/toast_bread-rollouts-2.outcomes.json}
anchor: {window: 10, eps: 0.01, max_anchors: 10}
imagine: {k1: 32, horizon: 48, seed: 0}
calibrate: {sources: [demo, rollout], failures: whole, quantile: 0.001, margin: 1.5}   # all real episodes (docs/calibrate.md)
filter: {k2: 8, tau_p: 0.05, workspace: [0.2, 0.8, -0.45, 0.45, 0.0, 0.6]}
label: {ratio: "1:16"}   # real:imagined, the largest (and best) ratio of the paper's Table 4
d_train: {start: demos}   # Algorithm 1, line 2: D_train ← D_demo (mark demos source: demo); annotated adds the rest
# On a GPU host (docs/gpu.md), the paper's models:
#   value: {type: idvm, train: {epochs: 20, image_size: 224, backbone: "dinov2:weights/dinov2-with-registers-base"}}
#   generator: {type: wan, checkpoint: ckpt/wan}          # tacodata wan train … --base weights/Wan2.2-TI2V-5B-Diffusers
# (the CNN value backbone and the vtdit generator below are the CPU fallback)
backends:
  value: {type: idvm, train: {epochs: 20, batch_size: 64, image_size: 224, backbone: cnn}}
  generator: {type: vtdit, train: {}}
