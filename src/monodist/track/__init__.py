"""Tracking on video: boxes -> tracks (ByteTrack-style), a depth filter per track, and the
forward-collision warning. Tracking runs between the distance step and the sinks:

    detections = distance(detector(frame))
    detections = tracker.step(detections, time_s)    # track_id, depth_smooth_m, closing, TTC
    detections = warn(detections)                    # in_path, warning
"""
