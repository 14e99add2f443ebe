"""
rosbag2 recording helpers, without ROS (rosbags + mcap only; the rclpy node is
``insar_metrology.nodes.recorder``).

- :class:`SegmentedBagWriter`: a split rosbag2 bag written through rosbags (layout in
  :mod:`.layout`);
- :class:`BagRecorder`: bounded queue + writer thread, drop counting, closing summary;
- :func:`salvage`: recover an unclosed recording after SIGKILL, or the good chunks of a damaged one;
- :func:`verify_bag`: check a bag (CRCs, framing, sqlite3 integrity) without changing it;
- :func:`read_messages`, :func:`topic_counts`, :func:`mcap_topic_counts`: read a bag back.
"""

from insar_metrology.bag.errors import BagError
from insar_metrology.bag.layout import SegmentInfo, TopicSpec
from insar_metrology.bag.qos import SubscriptionQos, adapt_to_publishers, qos_from_rmw
from insar_metrology.bag.read import BagMessage, mcap_topic_counts, read_messages, topic_counts
from insar_metrology.bag.recording import BagRecorder, RecorderConfig, RecordingSummary, TopicStats
from insar_metrology.bag.salvage import SalvageReport, salvage
from insar_metrology.bag.typeinfo import TypeDefinition, TypeResolver
from insar_metrology.bag.verify import VerifyReport, verify_bag
from insar_metrology.bag.writer import SegmentedBagWriter

__all__ = ['BagError', 'SegmentInfo', 'TopicSpec', 'SubscriptionQos', 'adapt_to_publishers',
           'qos_from_rmw', 'BagMessage', 'mcap_topic_counts', 'read_messages', 'topic_counts',
           'BagRecorder', 'RecorderConfig', 'RecordingSummary', 'TopicStats', 'SalvageReport',
           'salvage', 'TypeDefinition', 'TypeResolver', 'SegmentedBagWriter', 'VerifyReport',
           'verify_bag']
