"""SITL host side: JSBSim F450, PX4-style autopilot, MAVLink endpoint, world, camera, referee, clock."""
