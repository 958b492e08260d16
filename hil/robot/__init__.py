"""The robot side: KR120 kinematics (Pinocchio), the pybullet ceiling scene, execution and scoring.

Heavy libraries (pinocchio, pybullet) are imported inside the functions that need them.
"""
