"""A ROS 2 node as rmw_zenoh_cpp puts it on Zenoh, on one of our sessions: the node's liveliness
token, one token and one Zenoh publisher per ROS publisher, each sample with its attachment.

The only module of the bridge that touches zenoh (`schemas.bus.ZenohBus` lends its session): a
transient-local publisher (`/tf_static`) is a zenoh-ext AdvancedPublisher with a cache of `depth`
samples, publisher detection and sporadic heartbeats (0.5 s), as rmw_zenoh declares it, so that a
late-joining ROS subscription (an AdvancedSubscriber querying history) still gets it.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from agent.ros2 import rmw
from agent.ros2.messages import type_hash

log = logging.getLogger(__name__)

HEARTBEAT_S = 0.5  # rmw_zenoh's period of sample-miss heartbeats for reliable + transient local


class Ros2Publisher:
    def __init__(self, node: Ros2Node, entity_id: int, topic: str, ros_type: str, qos: rmw.Qos) -> None:
        import zenoh
        import zenoh.ext as zext

        self.topic, self.ros_type, self.qos = topic, ros_type, qos
        h = type_hash(ros_type)
        self.key = rmw.data_key(node.domain_id, topic, ros_type, h)
        self.token_key = rmw.topic_token(rmw.PUBLISHER, node.domain_id, node.zid, node.node_id, entity_id,
                                         node.namespace, node.name, topic, ros_type, h, qos)
        self.gid = rmw.gid(self.token_key)
        self.sequence_number = 0
        self._lock = threading.Lock()
        s = node.session
        reliability = zenoh.Reliability.RELIABLE if qos.reliability == rmw.RELIABLE else zenoh.Reliability.BEST_EFFORT
        congestion = (zenoh.CongestionControl.BLOCK if qos.history == rmw.KEEP_ALL and qos.reliability == rmw.RELIABLE
                      else zenoh.CongestionControl.DROP)
        if qos.durability == rmw.TRANSIENT_LOCAL:
            miss = (zext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=HEARTBEAT_S)
                    if qos.reliability == rmw.RELIABLE else None)
            self._pub: Any = zext.declare_advanced_publisher(
                s, self.key, congestion_control=congestion, reliability=reliability,
                cache=zext.CacheConfig(max_samples=qos.depth), publisher_detection=True,
                sample_miss_detection=miss)
        else:
            self._pub = s.declare_publisher(self.key, congestion_control=congestion, reliability=reliability)
        self._token = s.liveliness().declare_token(self.token_key)

    def publish(self, cdr: bytes) -> None:
        with self._lock:
            self.sequence_number += 1
            att = rmw.attachment(self.sequence_number, time.time_ns(), self.gid)
            self._pub.put(cdr, attachment=att)

    def close(self) -> None:
        for obj in (self._token, self._pub):
            try:
                obj.undeclare()
            except Exception as e:  # closed with its session already
                log.debug("undeclare: %s", e)


class Ros2Node:
    def __init__(self, session: Any, domain_id: int, name: str, namespace: str = "/") -> None:
        self.session, self.domain_id, self.name, self.namespace = session, int(domain_id), name, namespace
        self.zid = str(session.info.zid())
        self.node_id = 0
        self._next_id = 1
        self.token_key = rmw.node_token(self.domain_id, self.zid, self.node_id, namespace, name)
        self._token = session.liveliness().declare_token(self.token_key)
        self.publishers: list[Ros2Publisher] = []

    def advertise(self, topic: str, ros_type: str, qos: rmw.Qos) -> Ros2Publisher:
        pub = Ros2Publisher(self, self._next_id, topic, ros_type, qos)
        self._next_id += 1
        self.publishers.append(pub)
        log.info("ROS 2 publisher %s [%s] on %s", topic, ros_type, pub.key)
        return pub

    def close(self) -> None:
        for p in self.publishers:
            p.close()
        self.publishers.clear()
        try:
            self._token.undeclare()
        except Exception as e:
            log.debug("undeclare: %s", e)
