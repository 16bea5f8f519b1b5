# CRTK operating state (crtk_msgs/msg/OperatingState, as collaborative-robotics/crtk_msgs defines it)
# Standard states: DISABLED, ENABLED, PAUSED, FAULT
std_msgs/Header header
string state
bool is_homed
bool is_busy
