<?xml version='1.0'?>
<!DOCTYPE platform SYSTEM "https://simgrid.org/simgrid.dtd">
<!-- A commodity cluster: 4096 nodes of 32 cores on 10 Gb/s Ethernet, a
     two-level non-blocking fat tree (64 leaf switches of 64 nodes, 64 spine
     switches).  10 us per hop (MPI over TCP); the LV08 model stands for TCP
     (latency x13 for slow start, 97% of the link bandwidth). -->
<platform version="4.1">
  <config>
    <prop id="network/model" value="LV08"/>
  </config>
  <zone id="world" routing="Full">
    <cluster id="cluster-10gbe" prefix="node-" suffix="" radical="0-4095" speed="1Gf" core="32"
             bw="10Gbps" lat="10us" topology="FAT_TREE" topo_parameters="2;64,64;1,64;1,1"
             loopback_bw="100GBps" loopback_lat="0.1us"/>
  </zone>
</platform>
