"""The emulated X80 drive: motors, gearbox, road load, terrain and sensors (pure models) and the
process shell that speaks CAN."""
