"""services/dm: arrives with a later issue (see the README's roadmap); nothing here yet."""
