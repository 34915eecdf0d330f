<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS (2.x, ROS 2 Jazzy) profile for mambatrack_ros: use with
    export FASTRTPS_DEFAULT_PROFILES_FILE=$(pwd)/params/fastdds.xml
  WHY: the default shared-memory segment is 512 KiB, so a 640x512 rgb8 camera frame (about 1 MB) does not
  fit and falls back to UDP, where best-effort subscribers drop most frames. A 32 MiB segment keeps such
  frames in shared memory. UDP is kept as the fallback (and for discovery) but bound to the loopback
  interface, so nothing is sent off this machine. Remove the interfaceWhiteList entry to talk to other hosts.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>mambatrack_shm</transport_id>
        <type>SHM</type>
        <segment_size>33554432</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>mambatrack_udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="mambatrack_participant" is_default_profile="true">
      <rtps>
        <useBuiltinTransports>false</useBuiltinTransports>
        <userTransports>
          <transport_id>mambatrack_shm</transport_id>
          <transport_id>mambatrack_udp_loopback</transport_id>
        </userTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
