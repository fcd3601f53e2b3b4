"""ROS 2 interop: message encoding (:mod:`.messages`) and rmw_zenoh's naming (:mod:`.rmw`)."""
