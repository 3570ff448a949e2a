"""PX4's Zenoh bridge: CDR codec (``cdr``), px4_msgs types (``px4_msgs``), their check (``msg_check``)."""
