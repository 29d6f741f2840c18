"""Scene and robot descriptions, and the generator scripts that write them."""
