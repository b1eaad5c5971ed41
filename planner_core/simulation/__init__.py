"""The closed loop: observe, plan, step and monitor (`loop`), the tracker every learned planner
drives through, the rule-based expert that drives the procedural traffic, and the one ego
perturbation the OOD starts, the training augmentation and the viewers share."""
