"""ROS 2 bags in, Autoware predictions out (issue 34): the runtime on a drive recorded as a rosbag2.

    reader.py   BagReader: an MCAP or sqlite3 bag -> runtime Frames, one per lidar sweep, through the
                runtime's own streaming path (each sensor at its own rate and clock)
    writer.py   PredictionBagWriter: predictions -> autoware_perception_msgs/PredictedObjects, a
                visualization_msgs/MarkerArray and a diagnostic_msgs/DiagnosticArray health topic,
                with the input topics, into one MCAP file written atomically
    replay.py   replay_bag: reader -> Predictor.step -> writer (what ``plop-predict --bag`` runs)
    predictions.py  reads such an MCAP back (``plop-eval --predictions OUT.mcap``)
    topics.py   BagTopics: topics, frame ids, camera intrinsics, tolerances (``--topics topics.yaml``)
    msgs.py     the Autoware message definitions (autoware_msgs 1.x) registered with rosbags' type store
    cdr.py      the CDR encoders of the two large messages written every tick (PredictedObjects, MarkerArray)
    tf.py       quaternions, the tf tree, pose interpolation
    decode.py   PointCloud2 / Image / CompressedImage / TrackedObjects -> numpy
    errors.py   BagError, BagMessageError (names the topic and message), BagSupportError, TopicsConfigError

Nothing here is imported by ``import plop_runtime``; ``rosbags`` itself is imported only when a bag
is opened or written (the ``plop-runtime[rosbag]`` extra), with an error saying what to install.
"""
