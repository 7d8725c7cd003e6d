"""What every AntiGrounding service needs: keys, messages and codec, the Zenoh bridge, config, geometry, errors."""
