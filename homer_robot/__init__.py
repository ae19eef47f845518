"""homer_robot: the real TidyBot++ from HoMeR's side (the tidybot2 base/arm RPC protocol, frames, sensors)."""
