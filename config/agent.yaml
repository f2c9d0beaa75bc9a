# Parameters of the agent node (selfmon_ros/agent_node.py), read once at start:
#   ros2 run selfmon_ros agent --ros-args --params-file config/agent.yaml
# Any entry can be overridden after the file, e.g. `-p mode:=greedy -p checkpoint:=runs/best.pt`.
agent:
  ros__parameters:
    # Agent checkpoint written by `python -m selfmon_ros.agent train` (model config, vocabulary
    # and weights in one file). Empty = the shipped selfmon_ros/data/compact_synthetic.pt
    # (the compact model trained on the synthetic benchmark); the node refuses to start,
    # naming the path, when that file is missing.
    checkpoint: ""
    # greedy: the most probable action at every step, at most the checkpoint's max_steps moves.
    # progress: progress inference (Ma et al. 2019, sec. 3.3): when the progress monitor's
    #   estimate falls after a move, walk back and take the next best action there.
    #   An episode then makes up to max_steps + 2 * max_backtracks moves: give the sim a
    #   max_steps at least that large, or it ends long episodes early.
    mode: progress
    max_backtracks: -1     # progress mode: walk-backs per episode at most; -1 = the checkpoint's max_steps
    device: cpu            # torch device of the model (cpu, cuda, cuda:1, ...)
    threads: 0             # torch intra-op threads; 0 = torch's default
    cache_mb: 2.0          # projection cache (viewpoints seen, reused on revisits): bounds memory; 0 = 4096 viewpoints
    # Sizes past which a message is refused unread (logged, nothing changes).
    max_candidates: 64                # navigable candidates per step (R2R: at most 17)
    max_feature_values: 4096          # values per candidate feature row (the paper's: 2176)
    max_instruction_characters: 5000  # of an /episode_instruction
