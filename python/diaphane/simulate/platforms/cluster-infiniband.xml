<?xml version='1.0'?>
<!DOCTYPE platform SYSTEM "https://simgrid.org/simgrid.dtd">
<!-- An HPC cluster: 4096 nodes of 32 cores on a 100 Gb/s InfiniBand-class
     network (EDR), a two-level non-blocking fat tree (64 leaf switches of 64
     nodes, 64 spine switches), 1 us per hop; the CM02 model (no TCP
     correction: RDMA reaches the link rate). -->
<platform version="4.1">
  <config>
    <prop id="network/model" value="CM02"/>
  </config>
  <zone id="world" routing="Full">
    <cluster id="cluster-infiniband" prefix="node-" suffix="" radical="0-4095" speed="1Gf" core="32"
             bw="100Gbps" lat="1us" topology="FAT_TREE" topo_parameters="2;64,64;1,64;1,1"
             loopback_bw="100GBps" loopback_lat="0.1us"/>
  </zone>
</platform>
