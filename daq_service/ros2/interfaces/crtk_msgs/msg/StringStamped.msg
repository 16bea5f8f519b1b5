# A string with a header (crtk_msgs/msg/StringStamped, as collaborative-robotics/crtk_msgs defines it):
# CRTK's state_command; the field is named "string"
std_msgs/Header header
string string
