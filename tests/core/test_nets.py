"""The networks and the optimizer shared by the shield and MAPPO."""

from __future__ import annotations

import torch

from shieldkit.nets import GroupedMLP, adam


def test_fused_adam_takes_the_same_steps_as_torchs_reference_adam() -> None:
    torch.manual_seed(0)
    fused_net = GroupedMLP(2, 6, 5, (16, 16))
    plain_net = GroupedMLP(2, 6, 5, (16, 16))
    plain_net.load_state_dict(fused_net.state_dict())
    fused_opt = adam(fused_net.parameters(), 1e-3)
    plain_opt = torch.optim.Adam(plain_net.parameters(), lr=1e-3, foreach=False)
    for step in range(5):
        x = torch.randn(8, 2, 6, generator=torch.Generator().manual_seed(step))
        for net, opt in ((fused_net, fused_opt), (plain_net, plain_opt)):
            opt.zero_grad()
            net(x).square().mean().backward()
            opt.step()
    for fused, plain in zip(fused_net.parameters(), plain_net.parameters(), strict=True):
        torch.testing.assert_close(fused, plain, rtol=1e-5, atol=1e-6)
    assert fused_opt.defaults["fused"] is True
