"""services/fpga_bridge: arrives with a later issue (see the README's roadmap); nothing here yet."""
