"""The built-in lane-keeping world: roads, camera and renderer, conditions, vehicle, expert,
training, closed-loop laps and the study builder."""
