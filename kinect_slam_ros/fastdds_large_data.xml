<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS profile the kinect_slam nodes use unless a profile is configured already
     (kinect_slam_ros/transport.py). Images of 0.3-4 MB do not fit Fast DDS's default 512 KB
     shared-memory segment, so between processes on one machine they went over UDP in ~64 KB
     fragments: best-effort images were lost (bench_node_latency: 50 of 147 at 30 Hz), reliable
     ones stalled ~3 s (one heartbeat period) on every lost fragment. A 16 MiB segment carries
     them through shared memory (five queued VGA frames; three participants fit Docker's
     default 64 MB /dev/shm); UDPv4 stays for discovery and for other machines. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>kinect_slam_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>kinect_slam_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="kinect_slam_large_data" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>kinect_slam_shm</transport_id>
        <transport_id>kinect_slam_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
