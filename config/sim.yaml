# Parameters of the sim node, read once at start:
#   ros2 run selfmon_ros sim --ros-args --params-file config/sim.yaml
# Any entry can be overridden after the file, e.g. `-p name:=value`. What each one means (and
# its default) is its description in PARAMETERS of selfmon_ros/sim_config.py: `ros2 param describe /sim <name>`
# prints it for a running node.
sim:
  ros__parameters:
    dataset_dir: ''
    split: val_unseen
    connectivity_dir: ''
    features_file: ''
    feature_source: ''
    episodes: []
    max_episodes: 0
    max_steps: 20
    step_timeout: 5.0
    start_delay: 0.5
    feature_dim: 0
    exit_when_done: false
    wait_for_agent: true
    max_instruction_characters: 5000
    feature_check_limit: 20000
    motion: jump
    linear_speed: 0.5
    angular_speed: 1.0
    arrival_tolerance: 0.05
    concurrent_episodes: 1
    step_batches: false
    recorders: 0
    unrecorded_topics: []
