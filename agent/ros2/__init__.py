"""ROS 2 interop in the rmw_zenoh format: keys, liveliness tokens, attachments, CDR messages, the bridge."""
