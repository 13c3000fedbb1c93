"""The robot and the world: vehicle file -> MJCF, MuJoCo physics with named getters, and the plant
(plant.py: actuators, physics, power, sensors, a period natively). Imports no wire, FC or bench."""
