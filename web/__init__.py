"""The browser viewer and control panel (Viser)."""
