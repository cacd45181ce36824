<?xml version="1.0" encoding="UTF-8"?>
<!--
  kerb_scr: robot definition of the SCR bridge (10 cars; car i listens on UDP port 3001+i).
  Copyright (C) 2026 the kerb authors. SPDX-License-Identifier: GPL-2.0-or-later
-->
<!DOCTYPE params SYSTEM "../../libs/tgf/params.dtd">

<params name="kerb_scr" type="robotdef">
  <section name="Robots">
    <section name="index">
      <section name="0">
        <attstr name="name" val="kerb_scr 0"/>
        <attstr name="desc" val="SCR client on UDP port 3001+0 (kerb)"/>
        <attstr name="team" val="kerb"/>
        <attstr name="author" val="kerb"/>
        <attstr name="car name" val="car1-stock1"/>
        <attnum name="race number" val="30"/>
        <attnum name="red" val="0.1"/>
        <attnum name="green" val="0.6"/>
        <attnum name="blue" val="0.9"/>
      </section>
      <section name="1">
        <attstr name="name" val="kerb_scr 1"/>
        <attstr name="desc" val="SCR client on UDP port 3001+1 (kerb)"/>
        <attstr name="team" val="kerb"/>
        <attstr name="author" val="kerb"/>
        <attstr name="car name" val="car1-stock1"/>
        <attnum name="race number" val="31"/>
        <attnum name="red" val="0.1"/>
        <attnum name="green" val="0.6"/>
        <attnum name="blue" val="0.9"/>
      </section>
      <section name="2">
        <attstr name="name" val="kerb_scr 2"/>
        <attstr name="desc" val="SCR client on UDP port 3001+2 (kerb)"/>
        <attstr name="team" val="kerb"/>
        <attstr name="author" val="kerb"/>
        <attstr name="car name" val="car1-stock1"/>
        <attnum name="race number" val="32"/>
        <attnum name="red" val="0.1"/>
        <attnum name="green" val="0.6"/>
        <attnum name="blue" val="0.9"/>
      </section>
      <section name="3">
        <attstr name="name" val="kerb_scr 3"/>
        <attstr name="desc" val="SCR client on UDP port 3001+3 (kerb)"/>
        <attstr name="team" val="kerb"/>
        <attstr name="author" val="kerb"/>
        <attstr name="car name" val="car1-stock1"/>
        <attnum name="race number" val="33"/>
        <attnum name="red" val="0.1"/>
        <attnum name="green" val="0.6"/>
        <attnum name="blue" val="0.9"/>
      </section>
      <section name="4">
        <attstr name="name" val="kerb_scr 4"/>
        <attstr name="desc" val="SCR client on UDP port 3001+4 (kerb)"/>
        <attstr name="team" val="kerb"/>
        <attstr name="author" val="kerb"/>
        <attstr name="car name" val="car1-stock1"/>
        <attnum name="race number" val="34"/>
        <attnum name="red" val="0.1"/>
        <attnum name="green" val="0.6"/>
        <attnum name="blue" val="0.9"/>
      </section>
      <section name="5">
        <attstr name="name" val="kerb_scr 5"/>
        <attstr name="desc" val="SCR client on UDP port 3001+5 (kerb)"/>
        <attstr name="team" val="kerb"/>
        <attstr name="author" val="kerb"/>
        <attstr name="car name" val="car1-stock1"/>
        <attnum name="race number" val="35"/>
        <attnum name="red" val="0.1"/>
        <attnum name="green" val="0.6"/>
        <attnum name="blue" val="0.9"/>
      </section>
      <section name="6">
        <attstr name="name" val="kerb_scr 6"/>
        <attstr name="desc" val="SCR client on UDP port 3001+6 (kerb)"/>
        <attstr name="team" val="kerb"/>
        <attstr name="author" val="kerb"/>
        <attstr name="car name" val="car1-stock1"/>
        <attnum name="race number" val="36"/>
        <attnum name="red" val="0.1"/>
        <attnum name="green" val="0.6"/>
        <attnum name="blue" val="0.9"/>
      </section>
      <section name="7">
        <attstr name="name" val="kerb_scr 7"/>
        <attstr name="desc" val="SCR client on UDP port 3001+7 (kerb)"/>
        <attstr name="team" val="kerb"/>
        <attstr name="author" val="kerb"/>
        <attstr name="car name" val="car1-stock1"/>
        <attnum name="race number" val="37"/>
        <attnum name="red" val="0.1"/>
        <attnum name="green" val="0.6"/>
        <attnum name="blue" val="0.9"/>
      </section>
      <section name="8">
        <attstr name="name" val="kerb_scr 8"/>
        <attstr name="desc" val="SCR client on UDP port 3001+8 (kerb)"/>
        <attstr name="team" val="kerb"/>
        <attstr name="author" val="kerb"/>
        <attstr name="car name" val="car1-stock1"/>
        <attnum name="race number" val="38"/>
        <attnum name="red" val="0.1"/>
        <attnum name="green" val="0.6"/>
        <attnum name="blue" val="0.9"/>
      </section>
      <section name="9">
        <attstr name="name" val="kerb_scr 9"/>
        <attstr name="desc" val="SCR client on UDP port 3001+9 (kerb)"/>
        <attstr name="team" val="kerb"/>
        <attstr name="author" val="kerb"/>
        <attstr name="car name" val="car1-stock1"/>
        <attnum name="race number" val="39"/>
        <attnum name="red" val="0.1"/>
        <attnum name="green" val="0.6"/>
        <attnum name="blue" val="0.9"/>
      </section>
    </section>
  </section>
</params>
