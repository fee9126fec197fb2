"""A LeRobot calibration file the tests share (imported by name: tests/ is on the path)."""

# A calibration as lerobot-calibrate writes it for an SO-101 follower (values of the kind it
# records: half-turn homing offsets, ranges in offset Present_Position ticks; the elbow's range
# is lopsided, so its middle is not 2047, and the mid of wrist_flex falls on a half tick).
LEROBOT_FILE: dict[str, dict[str, int]] = {
    "shoulder_pan": {"id": 1, "drive_mode": 0, "homing_offset": -1470, "range_min": 758,
                     "range_max": 3292},
    "shoulder_lift": {"id": 2, "drive_mode": 0, "homing_offset": 157, "range_min": 822,
                      "range_max": 3226},
    "elbow_flex": {"id": 3, "drive_mode": 0, "homing_offset": -1096, "range_min": 882,
                   "range_max": 3100},
    "wrist_flex": {"id": 4, "drive_mode": 0, "homing_offset": 1179, "range_min": 887,
                   "range_max": 3146},
    "wrist_roll": {"id": 5, "drive_mode": 0, "homing_offset": -1504, "range_min": 133,
                   "range_max": 3970},
    "gripper": {"id": 6, "drive_mode": 0, "homing_offset": 1407, "range_min": 1990,
                "range_max": 3416},
}
