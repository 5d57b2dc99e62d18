# An FR3 with a front camera and two fingertip F/T sensors, recorded with `ros2 bag record -s mcap`.
# Validate against schemas/mapping.schema.json; see docs/ingest.md.
fps: 10
image_size: [224, 224]          # [height, width] of the dataset's frames (resized with INTER_AREA)
task: "insert the peg into the hole"
source: rollout                 # demo | rollout (default rollout)
outcome: unknown                # success | failure | unknown; markers may override per episode
time: log                       # log: MCAP log_time; header: header.stamp of each message
max_age_s: 0.2                  # drop a grid frame when a stream's chosen sample is older than this
robot: {robot: fr3, action_space: delta_ee, rotation: euler_xyz, frame: base}
cameras:
  front: {topic: /camera/front/image_raw/compressed, method: nearest}   # sensor_msgs/msg/CompressedImage
state:
  topic: /franka/joint_states                                           # sensor_msgs/msg/JointState
  joints: [fr3_joint1, fr3_joint2, fr3_joint3, fr3_joint4, fr3_joint5, fr3_joint6, fr3_joint7]
  gripper: [fr3_finger_joint1, fr3_finger_joint2]                       # summed: the opening in m
  method: previous
tactile:                                                                # geometry_msgs/msg/WrenchStamped
  left: {topic: /fingertip/left/wrench, method: mean}                   # mean over a 1/fps window
  right: {topic: /fingertip/right/wrench, method: mean}
action:
  topic: /tacodata/action                                               # std_msgs/msg/Float64MultiArray
  field: data                                                           # 7 numbers: dx dy dz drx dry drz gripper
  method: previous
# episodes: {topic: /episode_marker}   # std_msgs/msg/String "start"/"end" (or JSON) splits a file
