"""Everything that talks to another device or process (MAVLink, MQTT, I2C, logs)."""
