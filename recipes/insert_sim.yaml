# The simulated peg insertion (tacodata sim insert): failures jam on the chamfer.
name: insert_sim
description: Simulated FR3 inserts a peg into a 1.5 mm clearance hole; failures misalign and jam.
instruction: insert the peg into the hole
subtasks: [grasp the peg, insert the peg]
iterations: 2
data:
  sim: {task: insert, demos: 6, annotated: 12, rollouts: 12, size: 64, seed: 0}
anchor: {window: 3, eps: 0.01, max_anchors: 3}
imagine: {k1: 8, horizon: 12, seed: 0}
filter: {k2: 4, tau_p: 0.0}
label: {ratio: "1:1"}
backends:
  value: {type: idvm, train: {steps: 300, batch_size: 32, image_size: 64}}
  generator: {type: sim}
