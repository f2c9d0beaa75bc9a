# shellcheck shell=bash
# Source this file (`source scripts/ros_env.sh`) to keep ROS 2 / Fast DDS traffic of this
# shell and its children on 127.0.0.1. Mirrors selfmon_ros/ros_env.py (see its docstring
# for why each variable is set, and for the multi-host opt-in):
#   RMW_IMPLEMENTATION=rmw_fastrtps_cpp
#   FASTRTPS_DEFAULT_PROFILES_FILE / FASTDDS_DEFAULT_PROFILES_FILE = config/fastdds_localhost.xml
#   ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT   (LOCALHOST would add a non-whitelisted transport)
#   FASTDDS_BUILTIN_TRANSPORTS=SHM                 (only used if the profile fails to load)
#   ROS_DOMAIN_ID = $ROS_DOMAIN_ID if set, else derived from this shell's pid
# and unsets ROS_LOCALHOST_ONLY, ROS_STATIC_PEERS, ROS_DISCOVERY_SERVER.

_selfmon_ros_env() {
    local here profile domain_min=10 domain_max=101 domain_limit=232
    here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
    profile="$here/config/fastdds_localhost.xml"
    if [ ! -f "$profile" ]; then
        echo "ros_env.sh: Fast DDS profile not found: $profile" >&2
        return 1
    fi
    if [ -n "${ROS_DOMAIN_ID:-}" ]; then
        case "$ROS_DOMAIN_ID" in
            *[!0-9]*)
                echo "ros_env.sh: ROS_DOMAIN_ID must be an integer in 0..$domain_limit, got '$ROS_DOMAIN_ID'" >&2
                return 1 ;;
        esac
        if [ "$ROS_DOMAIN_ID" -gt "$domain_limit" ]; then
            echo "ros_env.sh: ROS_DOMAIN_ID must be an integer in 0..$domain_limit, got '$ROS_DOMAIN_ID'" >&2
            return 1
        fi
    else
        ROS_DOMAIN_ID=$(( $$ % (domain_max - domain_min + 1) + domain_min ))
    fi
    unset ROS_LOCALHOST_ONLY ROS_STATIC_PEERS ROS_DISCOVERY_SERVER
    export ROS_DOMAIN_ID
    export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
    export FASTRTPS_DEFAULT_PROFILES_FILE="$profile"
    export FASTDDS_DEFAULT_PROFILES_FILE="$profile"
    export ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT
    export FASTDDS_BUILTIN_TRANSPORTS=SHM
}

_selfmon_ros_env
_selfmon_ros_env_status=$?
unset -f _selfmon_ros_env
if [ "$_selfmon_ros_env_status" -ne 0 ]; then
    unset _selfmon_ros_env_status
    return 1 2>/dev/null || exit 1
fi
unset _selfmon_ros_env_status
