"""The built-in lane-keeping world (the simulator): roads, camera and renderer, conditions,
vehicle and plant, expert, training, laps and the study builder. It imports nothing above
the network and the captures."""
