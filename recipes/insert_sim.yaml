# The simulated peg insertion (tacodata sim insert): failures jam on the chamfer.
name: insert_sim
description: Simulated FR3 inserts a peg into a 1.5 mm clearance hole; failures misalign and jam.
instruction: insert the peg into the hole
subtasks: [grasp the peg, insert the peg]
iterations: 2
data:
  sim: {task: insert, demos: 6, annotated: 12, rollouts: 12, size: 64, seed: 0}
# The drop rule, as in wipe_whiteboard_sim.yaml: t* where p̂ falls by 0.3 within 3 frames. The stall
# rule (eps 0.01, until session 19) fired on the pause at the grasp: 15-25 frames before every
# jam, 0 of 47 failures within 3 frames of the simulator's onset, against 30 of 47 with this one
# (benchmarks/RESULTS-policy.md, session 19).
anchor: {window: 3, eps: -0.3, max_anchors: 3}
imagine: {k1: 8, horizon: 12, seed: 0}
filter: {k2: 4, tau_p: 0.0}
label: {ratio: "1:1"}
backends:
  value: {type: idvm, train: {steps: 300, batch_size: 32, image_size: 64}}
  generator: {type: sim}
