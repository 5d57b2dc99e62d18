# Reads back what `tacodata export DIR --format mcap` writes (one front camera), e.g. after
# editing the file in another tool: tacodata ingest real.mcap -o again --mapping this.yaml
fps: 10
image_size: [48, 48]
cameras:
  front: {topic: /camera/front}             # foxglove.CompressedImage (protobuf) JPEG
state:
  topic: /joint_states                      # JSON {name, position}
  joints: [joint1, joint2, joint3, joint4, joint5, joint6, joint7]
  gripper: [gripper]
tactile:
  left: {topic: /tactile/left}              # JSON {force{x,y,z}, torque{x,y,z}}
  right: {topic: /tactile/right}
action: {topic: /action, field: action}     # JSON {action[7]}
episodes: {topic: /tacodata/episode}        # JSON {event: start|end, task, source, outcome}
