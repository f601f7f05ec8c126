"""Helpers shared by the stages of every group: bad-input errors, ray casting and geometry,
random draws, table builders, the gripper model and its collision checks.
"""
