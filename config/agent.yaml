# Parameters of the agent node, read once at start:
#   ros2 run selfmon_ros agent --ros-args --params-file config/agent.yaml
# Any entry can be overridden after the file, e.g. `-p name:=value`. What each one means (and
# its default) is its description in PARAMETERS of selfmon_ros/agent_node_config.py: `ros2 param describe /agent <name>`
# prints it for a running node.
agent:
  ros__parameters:
    checkpoint: ''
    mode: progress
    max_backtracks: -1
    progress_margin: 0.0
    rollback_width: 5
    device: cpu
    threads: 0
    cache_mb: 2.0
    weight_precision: ''
    max_candidates: 64
    max_feature_values: 4096
    max_instruction_characters: 5000
    concurrent_episodes: 1
    recorders: 0
    unrecorded_topics: []
