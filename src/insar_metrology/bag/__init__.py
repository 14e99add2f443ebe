"""
rosbag2 recording helpers, without ROS (rosbags + mcap only; the rclpy node is
``insar_metrology.nodes.recorder``).

- :class:`SegmentedBagWriter`: a split rosbag2 bag written through rosbags (layout in
  :mod:`.layout`);
- :class:`BagRecorder`: bounded queue + writer thread, drop counting, closing summary;
- :func:`salvage`: recover an unclosed recording after SIGKILL;
- :func:`read_messages`, :func:`topic_counts`, :func:`mcap_topic_counts`: read a bag back.
"""

from .errors import BagError
from .layout import SegmentInfo, TopicSpec
from .qos import SubscriptionQos, adapt_to_publishers, qos_from_rmw
from .read import BagMessage, mcap_topic_counts, read_messages, topic_counts
from .recording import BagRecorder, RecorderConfig, RecordingSummary, TopicStats
from .salvage import SalvageReport, salvage
from .typeinfo import TypeDefinition, TypeResolver
from .writer import SegmentedBagWriter

__all__ = ['BagError', 'SegmentInfo', 'TopicSpec', 'SubscriptionQos', 'adapt_to_publishers',
           'qos_from_rmw', 'BagMessage', 'mcap_topic_counts', 'read_messages', 'topic_counts',
           'BagRecorder', 'RecorderConfig', 'RecordingSummary', 'TopicStats', 'SalvageReport',
           'salvage', 'TypeDefinition', 'TypeResolver', 'SegmentedBagWriter']
