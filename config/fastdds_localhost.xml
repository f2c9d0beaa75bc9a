<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS 2.14 (the version ROS 2 Jazzy ships) profile that keeps every DomainParticipant
  of a process on this machine: no socket is bound to, and no datagram is sent to, anything
  but 127.0.0.1.

  * Builtin transports (UDPv4 on every interface + shared memory) are replaced by a UDPv4
    transport restricted to the loopback interface and the shared-memory transport.
  * Discovery is unicast to 127.0.0.1 (the initial peer) instead of multicast, probing the
    ports of the first 32 participants of the domain, i.e. up to 32 ROS processes per host.

  Loaded through FASTRTPS_DEFAULT_PROFILES_FILE (Fast DDS 2.x reads that name, 3.x reads
  FASTDDS_DEFAULT_PROFILES_FILE); selfmon_ros/ros_env.py and scripts/ros_env.sh set both,
  together with ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT: with LOCALHOST, rmw_fastrtps
  appends a UDPv4 transport of its own, without this whitelist, which binds sockets on
  every interface.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>selfmon_udpv4_loopback</transport_id>
        <type>UDPv4</type>
        <maxInitialPeersRange>32</maxInitialPeersRange>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>selfmon_shm</transport_id>
        <type>SHM</type>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="selfmon_ros_loopback_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>selfmon_udpv4_loopback</transport_id>
          <transport_id>selfmon_shm</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
          <metatrafficUnicastLocatorList>
            <locator>
              <udpv4>
                <address>127.0.0.1</address>
              </udpv4>
            </locator>
          </metatrafficUnicastLocatorList>
          <!-- Announce every 0.2 s (default 3 s): processes started a moment apart on this
               host, such as evaluate's recorder and the agent, find each other within a
               few tenths of a second, and evaluate's domain probe can be short: a new node
               heard an idle one's endpoints within 0.62 s in 70 tries (p90 0.37 s), against
               0.89 s (p90 0.48 s) at 0.5 s. An idle node spends 0.3-0.4% of a core on it. -->
          <discovery_config>
            <leaseAnnouncement>
              <sec>0</sec>
              <nanosec>200000000</nanosec>
            </leaseAnnouncement>
          </discovery_config>
          <initialPeersList>
            <locator>
              <udpv4>
                <address>127.0.0.1</address>
              </udpv4>
            </locator>
          </initialPeersList>
        </builtin>
      </rtps>
    </participant>

    <!-- Reliable writers ask for acknowledgements every 0.1 s (default 3 s): a node that waits
         for its last messages to be acknowledged before it exits (the sim's results, at the
         end of an evaluate run) otherwise waits for the next heartbeat, seconds. -->
    <data_writer profile_name="selfmon_ros_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod>
          <sec>0</sec>
          <nanosec>100000000</nanosec>
        </heartbeatPeriod>
      </times>
    </data_writer>
  </profiles>
</dds>
