"""A sensor unit's frame sources: the sim's frames over Zenoh, or any OpenCV `VideoCapture`
(a camera device, a video file, an HTTP MJPEG or RTSP stream); and the sim's views served as
IP cameras (`mjpeg_server`)."""
