"""Networks, input normalizers and the acting policy (torch, no bus)."""
