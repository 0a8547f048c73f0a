"""projfusion_core: the ProjFusion calibrator and everything around it that is not ROS."""
