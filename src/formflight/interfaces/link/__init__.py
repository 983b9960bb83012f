"""Command links from the ground station to the vehicles: simulated radio, MAVLink."""
