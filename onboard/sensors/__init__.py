"""The car's sensor drivers: the camera (OpenCV, newest frame only), the YDLIDAR X2 on pyserial,
what a camera source string names, and the newest-value box their threads publish into."""
