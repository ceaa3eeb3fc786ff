"""kinect_slam_ros.transport: which processes get the shared-memory profile (no ROS needed)."""
import xml.etree.ElementTree as ElementTree

from kinect_slam_ros.transport import PROFILE, use_large_data_profile


def test_the_profile_is_chosen_only_where_dds_is_not_configured():
    environ = {}
    assert use_large_data_profile(environ)
    assert environ == {'FASTRTPS_DEFAULT_PROFILES_FILE': str(PROFILE)}
    for configured in ({'FASTRTPS_DEFAULT_PROFILES_FILE': '/etc/mine.xml'},
                       {'FASTDDS_DEFAULT_PROFILES_FILE': '/etc/mine.xml'},
                       {'FASTDDS_BUILTIN_TRANSPORTS': 'LARGE_DATA'},
                       {'RMW_IMPLEMENTATION': 'rmw_cyclonedds_cpp'}):
        environ = dict(configured)
        assert not use_large_data_profile(environ)
        assert environ == configured
    environ = {'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp'}
    assert use_large_data_profile(environ)


def test_the_profile_gives_shared_memory_room_for_a_float_vga_frame():
    namespace = {'p': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    root = ElementTree.parse(PROFILE).getroot()
    shm = [d for d in root.iterfind('p:transport_descriptors/p:transport_descriptor', namespace)
           if d.findtext('p:type', namespaces=namespace) == 'SHM']
    assert len(shm) == 1
    segment = int(shm[0].findtext('p:segment_size', namespaces=namespace))
    assert segment >= 5 * 640 * 480 * (3 + 4)  # a publisher's queue of 5 colour + depth pairs
    participant = root.find('p:participant', namespace)
    assert participant.get('is_default_profile') == 'true'
    used = [t.text for t in participant.iterfind('p:rtps/p:userTransports/p:transport_id',
                                                namespace)]
    assert shm[0].findtext('p:transport_id', namespaces=namespace) in used
    assert any(d.findtext('p:type', namespaces=namespace) == 'UDPv4'  # discovery, other hosts
               for d in root.iterfind('p:transport_descriptors/p:transport_descriptor',
                                      namespace)
               if d.findtext('p:transport_id', namespaces=namespace) in used)
