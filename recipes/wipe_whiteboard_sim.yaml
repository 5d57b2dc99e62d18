# The simulated whiteboard wipe (tacodata sim wipe_whiteboard): small enough for a CPU.
name: wipe_whiteboard_sim
description: Simulated FR3 wipes a mark; failures press too lightly.
instruction: wipe the mark off the whiteboard with the eraser
subtasks: [grasp the eraser, wipe off the mark]
iterations: 2
data:
  sim: {task: wipe_whiteboard, demos: 6, annotated: 12, rollouts: 12, size: 64, seed: 0}
# ε = −0.3: an anchor is where p̂ falls by 0.3 within 3 frames. With ε = 0.01 the small IDVM's
# plateaus (the descent to the eraser, the transport) fired 23 frames before the true onset, the
# failed rollouts' grasp got y = 0 and CFG-RL post-training stopped grasping (RESULTS-policy.md,
# session 6). The oracle's onset is still found: its target falls from +p to −p there.
anchor: {window: 3, eps: -0.3, max_anchors: 3}
imagine: {k1: 8, horizon: 12, seed: 0}
calibrate: {sources: [demo, rollout], failures: whole, quantile: 0.001, margin: 1.5}   # all real episodes (docs/calibrate.md)
filter: {k2: 4, tau_p: 0.0}
label: {ratio: "1:1"}
backends:
  value: {type: idvm, train: {steps: 300, batch_size: 32, image_size: 64}}
  generator: {type: sim}
